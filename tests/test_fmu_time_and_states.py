"""Issue 31, items 2, 3 and 8 (part), on both kinds of FMU (pythonfmu and native, the native ones as
FMI 2.0 and as FMI 3.0 FMUs: ``native3``, through tests/fmi3_view.py).

A communication point other than where the last step ended (forward too) is refused with one
message; a saved state with one bit flipped is refused by its checksum; fmi2FreeInstance twice
and calls after it are fmi2Error, not a crash (each probe in a process of its own).
"""

import ctypes
import subprocess
import sys
from pathlib import Path

import fmi3_view
import pytest
from test_native_robustness import Native
from test_robustness import ERROR, OK, Extracted, H

KINDS = ["pythonfmu", "native", "native3"]


@pytest.fixture(scope="module")
def plants(fmu_paths, native_fmu_paths, native3_fmu_paths, tmp_path_factory):
    return {"pythonfmu": Extracted(fmu_paths["plant"], tmp_path_factory.mktemp("py")),
            "native": Extracted(native_fmu_paths["plant"], tmp_path_factory.mktemp("native")),
            "native3": fmi3_view.Extracted3(native3_fmu_paths["plant"], tmp_path_factory.mktemp("native3"))}


def _paths(kind, fmu_paths, native_fmu_paths, native3_fmu_paths):
    return {"pythonfmu": fmu_paths, "native": native_fmu_paths, "native3": native3_fmu_paths}[kind]


def _plant(plants, kind):
    fmu = Native(plants[kind], kind)
    fmu.instance = "plant"
    assert fmu.init() == OK
    return fmu


@pytest.mark.parametrize("kind", KINDS)
def test_a_time_jump_forward_is_refused_with_one_message_in_both_kinds(plants, kind):
    fmu = _plant(plants, kind)
    fmu.drive(0, 1)  # the last step ended at t = 0.001
    before = fmu.reals()
    assert fmu.step(1e308, 1e-4) == ERROR
    assert fmu.errors()[-1] == (
        "doStep(t = 1e+308, h = 0.0001): the communication point must be where the last step ended, t = 0.001 "
        "(within 1e-09 relative); restore a saved FMU state to go elsewhere")
    assert fmu.step(0.0011, 1e-4) == ERROR  # a small jump too
    assert fmu.reals().tobytes() == before.tobytes()
    assert fmu.step(0.001 * (1 + 5e-10), H) == OK  # rounding is no jump
    fmu.free()


@pytest.mark.parametrize("kind", KINDS)
def test_the_first_step_starts_at_the_start_time(plants, kind):
    fmu = Native(plants[kind], kind)
    assert fmu.init(start=0.5) == OK
    assert fmu.step(0.0, H) == ERROR and "where the last step ended, t = 0.5 " in fmu.errors()[-1]
    assert fmu.step(0.5, H) == OK
    fmu.free()


@pytest.mark.parametrize("kind", KINDS)
def test_after_a_restored_state_the_next_step_continues_from_its_time(plants, kind):
    fmu = _plant(plants, kind)
    fmu.drive(0, 3)
    state = fmu.fmu.getFMUstate()  # at t = 0.003
    fmu.drive(3, 8)
    fmu.fmu.setFMUstate(state)
    assert fmu.step(8 * H, H) == ERROR and "t = 0.003 " in fmu.errors()[-1]
    assert fmu.step(3 * H, H) == OK
    # Through serialised bytes too.
    data = bytes(fmu.fmu.serializeFMUstate(state))
    fmu.drive(4, 6)
    restored = fmu.fmu.deSerializeFMUstate(data)
    fmu.fmu.setFMUstate(restored)
    assert fmu.step(3 * H, H) == OK
    fmu.fmu.freeFMUstate(restored)
    fmu.fmu.freeFMUstate(state)
    fmu.free()


@pytest.mark.parametrize("kind", KINDS)
def test_a_serialised_state_with_one_bit_flipped_is_refused(plants, kind):
    fmu = _plant(plants, kind)
    fmu.drive(0, 10)
    state = fmu.fmu.getFMUstate()
    good = bytes(fmu.fmu.serializeFMUstate(state))
    before = fmu.reals()
    refused = 0
    positions = range(len(good) // 3, len(good) - 12, max(1, len(good) // 40))  # the payload, not the header
    for at in positions:
        for bit in (0, 3, 6):
            data = bytearray(good)
            data[at] ^= 1 << bit
            handle = ctypes.c_void_p()
            buffer = (ctypes.c_char * len(data)).from_buffer_copy(bytes(data))
            del fmu.log[:]
            status = fmu.dll.fmi2DeSerializeFMUstate(fmu.c, buffer, len(data), ctypes.byref(handle))
            assert status == ERROR, (at, bit)
            (message,) = fmu.errors()
            refused += "checksum" in message.lower() or "crc-32" in message.lower()
    assert refused >= len(positions) * 3 - 3  # a flip may break the JSON or the text first (pythonfmu)
    assert fmu.reals().tobytes() == before.tobytes()
    restored = fmu.fmu.deSerializeFMUstate(good)  # the state as taken is fine
    fmu.fmu.setFMUstate(restored)
    fmu.fmu.freeFMUstate(restored)
    fmu.fmu.freeFMUstate(state)
    assert fmu.step(10 * H, H) == OK
    fmu.free()


_AFTER_FREE = r'''
import ctypes, sys, tempfile
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from cosim.hosting.fmu import fmi2_callbacks
path, probe = sys.argv[1], sys.argv[2]
md = read_model_description(path)
log = []
if md.fmiVersion == "3.0":  # FMI 2.0's calls made as FMI 3.0's (tests/fmi3_view.py)
    sys.path.insert(0, sys.argv[3])
    import fmi3_view
    extracted = fmi3_view.Extracted3(path, tempfile.mkdtemp())
    (_, c, dll), (_, d, _) = (fmi3_view.instance(extracted, name, False, log) for name in ("x", "other"))
else:
    callbacks = fmi2_callbacks(log)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier)
    fmu.instantiate(callbacks=callbacks)
    other = FMU2Slave(guid=md.guid, unzipDirectory=fmu.unzipDirectory, modelIdentifier=md.coSimulation.modelIdentifier)
    other.instantiate(callbacks=callbacks)  # a live one beside: it goes on
    dll, c, d = fmu.dll, fmu.component, other.component
for handle in (c, d):
    assert dll.fmi2SetupExperiment(handle, 0, 0.0, 0.0, 0, 0.0) == 0
    assert dll.fmi2EnterInitializationMode(handle) == 0
    assert dll.fmi2ExitInitializationMode(handle) == 0
dll.fmi2FreeInstance(c)
if probe == "free twice":
    dll.fmi2FreeInstance(c)
    statuses = []
elif probe == "doStep":
    statuses = [dll.fmi2DoStep(c, 0.0, 1e-3, 1)]
else:
    vr, value = (ctypes.c_uint * 1)(0), (ctypes.c_double * 1)()
    statuses = [dll.fmi2GetReal(c, vr, 1, value), dll.fmi2SetReal(c, vr, 1, value), dll.fmi2Reset(c),
                dll.fmi2Terminate(c)]
assert dll.fmi2DoStep(d, 0.0, 1e-3, 1) == 0
assert dll.fmi2Terminate(d) == 0
dll.fmi2FreeInstance(d)
print(statuses, len(log))
'''


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("probe", ["free twice", "doStep", "others"])
def test_calls_on_a_freed_instance_are_errors_not_crashes(fmu_paths, native_fmu_paths, native3_fmu_paths, kind,
                                                         probe):
    path = _paths(kind, fmu_paths, native_fmu_paths, native3_fmu_paths)["plant"]
    done = subprocess.run([sys.executable, "-c", _AFTER_FREE, str(path), probe, str(Path(__file__).parent)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    statuses, messages = done.stdout.split("]")
    assert all(int(s) == ERROR for s in statuses.strip("[ ").split(",") if s.strip()), statuses
    assert int(messages) == 0  # quietly: a freed instance has no logger


_MANY = r'''
import ctypes, random, sys
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from cosim.hosting.fmu import fmi2_callbacks
path = sys.argv[1]
md = read_model_description(path)
callbacks = fmi2_callbacks([])
host = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier)
host.instantiate(callbacks=callbacks)
dll, guid = host.dll, md.guid.encode()
made = [dll.fmi2Instantiate(b"x", 1, guid, b"file:///tmp", ctypes.byref(callbacks), 0, 0) for _ in range(200)]
random.seed(1)
freed = random.sample(made, 150)
for c in freed:
    dll.fmi2FreeInstance(c)
for c in made:  # a freed one refused (unless its memory went to a new instance: none made since)
    assert dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == (3 if c in freed else 0)
again = [dll.fmi2Instantiate(b"y", 1, guid, b"file:///tmp", ctypes.byref(callbacks), 0, 0) for _ in range(100)]
for c in again + [c for c in made if c not in freed]:
    assert dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == 0
    dll.fmi2FreeInstance(c)
    dll.fmi2FreeInstance(c)
print("ok")
'''


def test_the_native_registry_holds_many_instances_freed_in_any_order(native_fmu_paths):
    # More live instances than a block of the registry's slots, freed in a shuffled order.
    done = subprocess.run([sys.executable, "-c", _MANY, str(native_fmu_paths["plant"])], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]
