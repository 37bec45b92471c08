"""A refused step leaves no trace: after it, the instance goes on exactly as one that never saw it.

The FMU adapter refuses a step whose result is not finite and puts back what the step changed,
from the core's snapshot (``Core.snapshot`` / ``Core.restore_step``).  For every one of the six
FMUs, an input that the input checks accept (finite) but that overflows inside the step makes
the step refused; then the saved FMU state must be unchanged, and with the input set back the
instance must give, bit for bit, what an instance that never saw the refused step gives.  That
holds only if the snapshot covers every piece of state a step changes: EpsSystem's inner plant
and controller, its vibration filter, the Vehicle's lateral velocity, the Driver's table search.
"""

import ctypes
import json
import math

import numpy as np
import pytest
from test_robustness import ERROR, OK, Extracted, make, seal

from cosim.models import (
    ControllerCore,
    DriverCore,
    PlantCore,
    SystemCore,
    TireCore,
    VehicleCore,
)

H = 1e-3
TABLE = "0,0; 0.005,0.1; 0.0105,0.05; 0.02,0.3; 1,0"

# instance -> (parameters, inputs at step k, the overflowing input)
CASES = {
    "plant": ({}, lambda k: {"tau_h": 3.0 * math.sin(0.2 * k), "tau_a_ref": 5.0 * math.sin(0.3 * k),
                             "tau_l": -2.0 * math.cos(0.1 * k)}, {"tau_h": 1e308}),
    "controller": ({}, lambda k: {"tau_s": 5.0 * math.sin(0.4 * k), "v_car": 3.0 + math.sin(0.1 * k)},
                   {"tau_s": 1e308}),
    "tire": ({}, lambda k: {"theta_2": 0.9 * math.sin(0.25 * k), "v_car": 2.0}, {"theta_2": 1e308}),
    # A table, so that the step moves the table search to another interval.
    "driver": ({"angle_table": TABLE},
               lambda k: {"theta_1": 0.4 * math.sin(0.15 * k), "omega_1": 6.0 * math.cos(0.15 * k)},
               {"theta_1": 1e308}),
    "system": ({"Ts": 2e-4, "vib_start": 0.002},
               lambda k: {"tau_h": 4.0 * math.sin(0.05 * k) + 0.5 * math.sin(1.3 * k),
                          "tau_l": 6.0 * math.sin(0.02 * k), "v_car": 5.0 + 3.0 * math.sin(0.01 * k)},
               {"tau_h": 1e308}),
    "vehicle": ({}, lambda k: {"theta_2": 0.6 * math.sin(0.03 * k), "v_car": 14.0}, {"theta_2": 1e308}),
}

CORES = {"plant": PlantCore, "controller": ControllerCore, "tire": TireCore, "driver": DriverCore,
         "system": SystemCore, "vehicle": VehicleCore}

BEFORE, AFTER = 10, 15  # steps before the refused one, and after it


@pytest.fixture(scope="module")
def fmus(fmu_paths, tmp_path_factory):
    return {name: Extracted(fmu_paths[name], tmp_path_factory.mktemp(name)) for name in CASES}


def _drive(fmu, inputs, k0, k1):
    rows = []
    for k in range(k0, k1):
        assert fmu.set_real(inputs(k)) == OK
        assert fmu.step(k * H, H) == OK, fmu.log
        rows.append(fmu.reals())
    return np.array(rows)


@pytest.mark.parametrize("instance", list(CASES))
def test_after_a_refused_step_the_fmu_goes_on_as_if_it_never_happened(fmus, instance):
    params, inputs, huge = CASES[instance]
    reference, fmu = make(fmus, instance, "reference"), make(fmus, instance, "refused")
    assert reference.init(params) == OK and fmu.init(params) == OK
    _drive(reference, inputs, 0, BEFORE)
    _drive(fmu, inputs, 0, BEFORE)
    outputs_before, state_before = fmu.reals(), fmu.state_json()

    assert fmu.set_real({**inputs(BEFORE), **huge}) == OK
    assert fmu.step(BEFORE * H, H) == ERROR
    (message,) = fmu.errors()
    assert "not finite" in message and "the state is unchanged" in message
    assert fmu.set_real(inputs(BEFORE - 1)) == OK  # the inputs of the last step taken
    assert fmu.reals().tobytes() == outputs_before.tobytes()
    assert fmu.state_json() == state_before  # inner cores included

    expected = _drive(reference, inputs, BEFORE, BEFORE + AFTER)
    got = _drive(fmu, inputs, BEFORE, BEFORE + AFTER)
    assert got.tobytes() == expected.tobytes()
    reference.free()
    fmu.free()


@pytest.mark.parametrize("instance", list(CASES))
def test_restore_step_puts_back_every_state_the_core_step_changed(instance):
    """The adapter's mechanism on the cores: snapshot after a step, restore after an overflowing one."""
    params, inputs, huge = CASES[instance]
    reference, core = CORES[instance](**params), CORES[instance](**params)
    for each in (reference, core):
        for name, value in inputs(0).items():
            each.set(name, value)
        each.initialize(0.0)
        for k in range(BEFORE):
            for name, value in inputs(k).items():
                each.set(name, value)
            each.step(k * H, H)
    snapshot = core.snapshot()
    state = json.loads(json.dumps(core.get_state()))
    for name, value in {**inputs(BEFORE), **huge}.items():
        core.set(name, value)
    try:
        core.step(BEFORE * H, H)
    except (OverflowError, ValueError):
        pass
    assert not math.isfinite(_snapshot_total(core))
    core.restore_step(snapshot)
    for name, value in inputs(BEFORE - 1).items():
        core.set(name, value)
    assert json.loads(json.dumps(core.get_state())) == state
    for k in range(BEFORE, BEFORE + AFTER):
        for each in (reference, core):
            for name, value in inputs(k).items():
                each.set(name, value)
            each.step(k * H, H)
        assert core.get_state() == reference.get_state()


def _snapshot_total(core):
    return core.snapshot_total(core.snapshot())


# --- EpsSystem's nested state, deserialised ---------------------------------------------------

def _edited(good, change):
    state = json.loads(json.dumps(good))
    change(state)
    return seal(json.dumps(state).encode())


def _inner_cases(good):
    def inner(part, key, value):
        return lambda state: state["core"][part].__setitem__(key, value)

    def pop(part, key):
        return lambda state: state["core"][part].pop(key)

    return {
        "a string for a float in the plant": (inner("_plant", "theta_1", "1.0"), "theta_1 is a str"),
        "a string for an input in the plant": (inner("_plant", "tau_a_ref", "0"), "tau_a_ref is a str"),
        "NaN in the plant": (inner("_plant", "omega_2", math.nan), "omega_2 = nan is not finite"),
        "infinity in the controller's memory": (
            inner("_controller", "_memory", [math.inf] * len(good["core"]["_controller"]["_memory"])),
            "_memory holds inf"),
        "a missing key in the controller": (pop("_controller", "_next_sample"), "missing _next_sample"),
        "an unknown key in the plant": (inner("_plant", "evil", 1.0), "unknown evil"),
        "an invalid inner parameter": (inner("_plant", "J1", 0.0), "J1 = 0.0 is out of range"),
        "an inner parameter other than the outer one": (inner("_plant", "J1", 0.05), "differs from the outer"),
        "an uninitialised controller": (inner("_controller", "initialized", False), "initialized is False"),
        "a list for the plant": (lambda s: s["core"].__setitem__("_plant", [1.0]), "_plant is a list"),
    }


def test_deserialising_an_eps_system_state_validates_its_inner_cores(fmus):
    params, inputs, _ = CASES["system"]
    fmu = make(fmus, "system")
    assert fmu.init(params) == OK
    _drive(fmu, inputs, 0, BEFORE)
    good = fmu.state_json()
    expected = fmu.reals()
    for case, (change, reason) in _inner_cases(good).items():
        del fmu.log[:]
        data = _edited(good, change)
        handle = ctypes.c_void_p()
        buffer = ctypes.create_string_buffer(data, len(data))
        status = fmu.dll.fmi2DeSerializeFMUstate(fmu.c, buffer, len(data), ctypes.byref(handle))
        assert status == ERROR, case
        (message,) = fmu.errors()
        assert reason in message, (case, message)
        assert fmu.reals().tobytes() == expected.tobytes(), case
    # The instance is still usable: it steps on, and a good state still loads.
    _drive(fmu, inputs, BEFORE, BEFORE + 3)
    data = seal(json.dumps(good).encode())
    handle = fmu.fmu.deSerializeFMUstate(data)
    assert fmu.dll.fmi2SetFMUstate(fmu.c, handle) == OK
    fmu.fmu.freeFMUstate(handle)
    assert fmu.reals().tobytes() == expected.tobytes()
    assert np.all(np.isfinite(_drive(fmu, inputs, BEFORE, BEFORE + 3)))
    fmu.free()
