"""FMU state: canGetAndSetFMUstate and canSerializeFMUstate tell the truth.

For each of the four FMUs, driven through fmpy's ``FMU2Slave`` (the raw FMI
2.0 calls, no fmpy simulate loop):

* a run restored at ``t1`` reproduces an uninterrupted run from ``t1`` bit
  for bit (every Real variable compared as bytes), after the instance was
  driven elsewhere in between, and again when the same state is restored a
  second time (restoring must copy, not alias, the state's lists);
* a serialised state restored into a second instance of the same FMU, set up
  with other parameters and driven elsewhere, reproduces the same run;
* getting, serialising, de-serialising and freeing states does not leak.

The states are exercised where they carry memory: the plant's five
integrator states (angles, velocities, motor torque ``tau_a``), all four
controller compensator memories with a sample time that does not divide the
communication step (the sample counter matters), the tire's hysteresis swept
past ``theta_max`` in both directions with automatic park/drive switching,
and the driver's tabulated command.

The plain-Python cores are checked too: ``get_state`` is JSON-compatible
(pythonfmu serialises with ``json.dumps``, and a Python exception inside any
FMI call is fatal to the instance), shares no mutable object with the core,
and restores every attribute.
"""

import copy
import json
import math
import tracemalloc
from ctypes import byref

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from test_robustness import unseal

from cosim.models import CORES

H = 1e-3  # communication step
N1 = 150  # steps before the state is saved, t1 = N1*H
N2 = 150  # steps compared after t1

# Parameters that make every internal memory matter (set on the first instance only).
PARAMS = {
    "plant": {"F_c": 1.5, "omega_m": 400.0, "theta_1_start": 0.05},
    # 4 sections; Ts = 0.4 ms gives 2 or 3 samples per 1 ms step.
    "controller": {"n_sections": 4, "p_4": 300.0, "z_4": 40.0, "Ts": 4e-4},
    "tire": {"mode": 0, "theta_max": 0.3, "v_park_max": 0.5},
    "driver": {"angle_table": "0,0; 0.05,0.4; 0.12,-0.3; 0.2,0.6; 0.3,0.1", "Kd": 2.0},
}


def _inputs(instance, t, flip=False):
    """Deterministic inputs at time ``t``; ``flip`` gives another trajectory."""
    s = -2.0 if flip else 1.0
    if instance == "plant":
        return {"tau_h": s * 3.0 * math.sin(2 * math.pi * 4 * t),
                "tau_a_ref": s * 20.0 * math.sin(2 * math.pi * 9 * t + 0.3),
                "tau_l": s * 8.0 * math.cos(2 * math.pi * 6 * t)}
    if instance == "controller":
        return {"tau_s": s * 6.0 * math.sin(2 * math.pi * 5 * t),
                "v_car": 15.0 + s * 12.0 * math.sin(2 * math.pi * 3 * t)}
    if instance == "tire":
        return {"theta_2": s * 1.2 * math.sin(2 * math.pi * 4 * t),
                "v_car": 0.45 + s * 0.2 * math.sin(2 * math.pi * 7 * t)}
    return {"theta_1": s * 0.5 * math.sin(2 * math.pi * 3 * t),
            "omega_1": s * 2.0 * math.cos(2 * math.pi * 3 * t)}


class _Fmu:
    """One extracted FMU and the value references of its variables."""

    def __init__(self, path, tmp_path):
        self.md = read_model_description(str(path))
        self.dir = extract(str(path), unzipdir=str(tmp_path))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.types = {v.name: v.type for v in self.md.modelVariables}
        self.real_vrs = [v.valueReference for v in self.md.modelVariables if v.type == "Real"]
        self.real_names = [v.name for v in self.md.modelVariables if v.type == "Real"]

    def instance(self, name, params=None):
        fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self.dir,
                        modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName=name)
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        for key, value in (params or {}).items():
            vr = [self.vr[key]]
            kind = self.types[key]
            if kind == "Real":
                fmu.setReal(vr, [float(value)])
            elif kind == "Integer":
                fmu.setInteger(vr, [int(value)])
            else:
                fmu.setString(vr, [value])
        fmu.exitInitializationMode()
        return fmu

    def run(self, fmu, instance, k0, n, flip=False):
        """Steps k0 .. k0+n-1; every Real variable after each step, as one array."""
        rows = []
        for k in range(k0, k0 + n):
            t = k * H
            values = _inputs(instance, t, flip)
            fmu.setReal([self.vr[name] for name in values], list(values.values()))
            fmu.doStep(currentCommunicationPoint=t, communicationStepSize=H)  # raises unless OK
            rows.append(fmu.getReal(self.real_vrs))
        return np.array(rows, dtype=np.float64)


def _close(fmu):
    fmu.terminate()
    fmu.freeInstance()


def _assert_bitwise_equal(actual, expected, names, what):
    assert actual.shape == expected.shape
    if actual.tobytes() != expected.tobytes():
        diff = actual.view(np.uint64) != expected.view(np.uint64)
        row, col = np.argwhere(diff)[0]
        pytest.fail(f"{what}: first difference at step {row} in {names[col]}: "
                    f"{actual[row, col]!r} != {expected[row, col]!r} ({int(diff.sum())} values differ)")


@pytest.fixture(scope="module")
def extracted(fmu_paths, tmp_path_factory):
    return {name: _Fmu(path, tmp_path_factory.mktemp(name)) for name, path in fmu_paths.items()}


INSTANCES = ["plant", "controller", "tire", "driver"]


@pytest.mark.parametrize("instance", INSTANCES)
def test_capabilities_declared(extracted, instance):
    cs = extracted[instance].md.coSimulation
    assert cs.canGetAndSetFMUstate and cs.canSerializeFMUstate


@pytest.mark.parametrize("instance", INSTANCES)
def test_restore_reproduces_run_bit_for_bit(extracted, instance):
    fmu_file = extracted[instance]
    params = PARAMS[instance]

    # The reference: one uninterrupted run, no state calls at all.
    ref_fmu = fmu_file.instance("ref", params)
    fmu_file.run(ref_fmu, instance, 0, N1)
    reference = fmu_file.run(ref_fmu, instance, N1, N2)
    _close(ref_fmu)
    assert np.all(np.isfinite(reference))

    fmu = fmu_file.instance("a", params)
    fmu_file.run(fmu, instance, 0, N1)
    state = fmu.getFMUstate()
    serialized = fmu.serializeFMUstate(state)

    # Drive the instance elsewhere, so that everything the state holds has moved.
    elsewhere = fmu_file.run(fmu, instance, N1, N2, flip=True)
    assert elsewhere.tobytes() != reference.tobytes()

    fmu.setFMUstate(state)
    _assert_bitwise_equal(fmu_file.run(fmu, instance, N1, N2), reference, fmu_file.real_names,
                          "first restore")
    # The same state once more: the run after the first restore must not have changed it.
    fmu.setFMUstate(state)
    _assert_bitwise_equal(fmu_file.run(fmu, instance, N1, N2), reference, fmu_file.real_names,
                          "second restore of the same state")
    # Taking the state did not change it either: it serialises as before.
    assert fmu.serializeFMUstate(state) == serialized
    fmu.freeFMUstate(state)

    # A second instance of the same FMU: default parameters, driven elsewhere,
    # then the de-serialised state of the first.
    other = fmu_file.instance("b")
    fmu_file.run(other, instance, 0, N1 + 7, flip=True)
    restored = other.deSerializeFMUstate(serialized)
    assert other.serializeFMUstate(restored) == serialized
    other.setFMUstate(restored)
    _assert_bitwise_equal(fmu_file.run(other, instance, N1, N2), reference, fmu_file.real_names,
                          "de-serialised state in a second instance")
    other.setFMUstate(restored)
    _assert_bitwise_equal(fmu_file.run(other, instance, N1, N2), reference, fmu_file.real_names,
                          "de-serialised state restored twice")
    other.freeFMUstate(restored)

    # The first instance keeps working after its state was freed, and the
    # serialised state still restores into it.
    again = fmu.deSerializeFMUstate(serialized)
    fmu.setFMUstate(again)
    fmu.freeFMUstate(again)
    _assert_bitwise_equal(fmu_file.run(fmu, instance, N1, N2), reference, fmu_file.real_names,
                          "state freed right after restoring")
    _close(other)
    _close(fmu)


@pytest.mark.parametrize("instance", INSTANCES)
def test_serialized_state_is_complete_json(extracted, instance):
    """The serialised state holds every declared variable and the core's memories."""
    fmu_file = extracted[instance]
    fmu = fmu_file.instance("json", PARAMS[instance])
    fmu_file.run(fmu, instance, 0, 20)
    state = fmu.getFMUstate()
    data = json.loads(unseal(fmu.serializeFMUstate(state)))
    fmu.freeFMUstate(state)
    _close(fmu)
    core = data["core"]
    assert set(fmu_file.vr) <= set(core)
    assert core["initialized"] is True
    expected = CORES[instance]()
    for key, value in PARAMS[instance].items():
        expected.set(key, value)
    expected.initialize(0.0)
    for k in range(20):
        for key, value in _inputs(instance, k * H).items():
            expected.set(key, value)
        expected.step(k * H, H)
    # The FMU's state is exactly the core's state, private memories included.
    assert core == json.loads(json.dumps(expected.get_state()))


def _memory_growth(action, n):
    """Bytes still allocated by Python after ``n`` calls of ``action``."""
    action()  # warm up caches
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(n):
            action()
        return tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("instance", INSTANCES)
def test_freeing_states_does_not_leak(extracted, instance):
    fmu_file = extracted[instance]
    fmu = fmu_file.instance("leak", PARAMS[instance])
    fmu_file.run(fmu, instance, 0, 10)
    state = fmu.getFMUstate()
    serialized = fmu.serializeFMUstate(state)
    n = 300

    def get_and_free():
        fmu.freeFMUstate(fmu.getFMUstate())

    def round_trip():
        restored = fmu.deSerializeFMUstate(fmu.serializeFMUstate(state))
        fmu.setFMUstate(restored)
        fmu.freeFMUstate(restored)

    kept = []
    held = _memory_growth(lambda: kept.append(fmu.getFMUstate()), n)
    for s in kept:
        fmu.freeFMUstate(s)
    # The measurement sees states that are not freed (about 1 kB each) ...
    assert held > 500 * n
    # ... and freed ones leave (almost) nothing behind: a few kB of caches at
    # most, whatever n (the smaller of two measurements).
    assert min(_memory_growth(get_and_free, n) for _ in range(2)) < held / 10
    assert min(_memory_growth(round_trip, n) for _ in range(2)) < held / 10

    # Freeing the state the instance was restored from leaves the instance intact.
    fmu.setFMUstate(state)
    fmu.freeFMUstate(state)
    after_free = fmu_file.run(fmu, instance, 10, 5)
    restored = fmu.deSerializeFMUstate(serialized)
    fmu.setFMUstate(restored)
    fmu.freeFMUstate(restored)
    _assert_bitwise_equal(fmu_file.run(fmu, instance, 10, 5), after_free, fmu_file.real_names,
                          "restored after freeing")
    _close(fmu)


@pytest.mark.parametrize("instance", ["plant", "controller"])
def test_get_state_into_existing_handle(extracted, instance):
    """fmi2GetFMUstate with *FMUstate != NULL (update a saved state) gives the new state.

    pythonfmu 0.7.0 replaces the handle and never frees the object it held
    (about 1 kB): hosts that overwrite one saved state over and over should
    free it and get a new one instead.
    """
    fmu_file = extracted[instance]
    fmu = fmu_file.instance("reuse", PARAMS[instance])
    fmu_file.run(fmu, instance, 0, 20)
    state = fmu.getFMUstate()
    fmu_file.run(fmu, instance, 20, N1 - 20)
    assert fmu.fmi2GetFMUstate(fmu.component, byref(state)) == 0
    reference = fmu_file.run(fmu, instance, N1, 30)
    fmu.setFMUstate(state)
    _assert_bitwise_equal(fmu_file.run(fmu, instance, N1, 30), reference, fmu_file.real_names,
                          "state updated in place")
    fmu.freeFMUstate(state)
    _close(fmu)


# --- the plain-Python cores behind the FMUs ---------------------------------------------


def _driven_core(instance, n, flip=False, params=True):
    core = CORES[instance]()
    for key, value in (PARAMS[instance] if params else {}).items():
        core.set(key, value)
    core.initialize(0.0)
    for k in range(n):
        for key, value in _inputs(instance, k * H, flip).items():
            core.set(key, value)
        core.step(k * H, H)
    return core


def _mutables(value):
    if isinstance(value, (list, dict, set)):
        yield value
        for item in (value.values() if isinstance(value, dict) else value):
            yield from _mutables(item)


@pytest.mark.parametrize("instance", INSTANCES)
def test_core_state_is_a_complete_independent_json_copy(instance):
    core = _driven_core(instance, 40)
    state = core.get_state()
    assert json.loads(json.dumps(state)) == state
    assert set(state) == set(vars(core))
    # No mutable object in the state is shared with the core.
    shared = {id(m) for m in _mutables(vars(core))} & {id(m) for m in _mutables(state)}
    assert not shared

    saved = copy.deepcopy(state)
    other = _driven_core(instance, 55, flip=True, params=False)
    other.set_state(json.loads(json.dumps(state)))
    assert vars(other) == vars(core)
    # Restoring did not alias: stepping the restored core leaves the state untouched.
    other.set_state(state)
    for k in range(40, 60):
        for c in (core, other):
            for key, value in _inputs(instance, k * H).items():
                c.set(key, value)
            c.step(k * H, H)
        assert vars(other) == vars(core)
    assert state == saved
